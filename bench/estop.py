"""Benchmark script: same as `skylane bench estop` (prints a table; --json FILE writes the numbers)."""
import sys

from services.bench.main import main

if __name__ == "__main__":
    sys.exit(main(["estop", *sys.argv[1:]]))
