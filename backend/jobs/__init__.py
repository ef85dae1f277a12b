"""Jobs: the `jobs` table is the truth; huey only carries job ids to workers."""
