"""The ``selfpose`` command line: the edge where flows are started and errors become exit codes."""
