"""`python -m fabslam` runs the command line."""

import sys

from fabslam.cli.main import main

sys.exit(main())
