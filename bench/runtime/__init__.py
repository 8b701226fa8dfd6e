"""The execution runtime: batches of jobs on Dask (a local cluster forked from a warm server) or in-process."""
