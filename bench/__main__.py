"""`python -m bench` (`make bench`): every section, or those named by --only."""

import sys

from bench.run import main

sys.exit(main())
