"""Command-line tools behind ``scripts/``: argparse, one JSON object on stdout, exit codes 0/1/2."""
