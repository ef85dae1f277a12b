"""What the 3D view draws, as data: the scene descriptions of projects and planning sessions."""
