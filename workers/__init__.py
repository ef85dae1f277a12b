"""dlolab workers: pure pipelines and the job entry points that run them."""
