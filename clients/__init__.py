"""gssc-serve clients: the Python client, the `gssc` command line, batch refinement and benchmarks."""
