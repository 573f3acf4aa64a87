"""Benchmark script: same as `skylane bench rtf` (prints a table; --json FILE writes the numbers)."""
import sys

from services.bench.main import main

if __name__ == "__main__":
    sys.exit(main(["rtf", *sys.argv[1:]]))
