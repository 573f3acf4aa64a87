"""Benchmark script: same as `skylane bench latency` (prints a table; --json FILE writes the numbers)."""
import sys

from services.bench.main import main

if __name__ == "__main__":
    sys.exit(main(["latency", *sys.argv[1:]]))
