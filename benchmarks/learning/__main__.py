import sys

from benchmarks.learning.cli import main

sys.exit(main())
