"""`python -m safe_metarl.report`."""

import sys

from safe_metarl.report import main

sys.exit(main())
