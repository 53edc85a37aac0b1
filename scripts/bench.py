#!/usr/bin/env python
"""Benchmark the paper's variants side by side (see `litevggt.bench` and docs/performance.md)."""
import sys

from litevggt.bench import main

if __name__ == "__main__":
    sys.exit(main())
