"""`python -m director`: the same command line as `director`."""

import sys

from director.cli import main

sys.exit(main())
