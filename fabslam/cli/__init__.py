"""The `fabslam` command line: argument parsing and one thin handler per command."""
