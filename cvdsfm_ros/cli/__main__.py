"""Allow ``python -m cvdsfm_ros.cli``."""

import sys

from cvdsfm_ros.cli import main

sys.exit(main())
