"""The system around the nodes: the session runner, the in-process pipeline, the command line."""
