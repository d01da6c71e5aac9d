"""tuner_echo_node: the production tuner_node with the benchmark's ping echo (see echo_node.py)."""
import sys

from benchmarks.echo_node import main

if __name__ == '__main__':
    sys.exit(main('tuner'))
