"""``python -m qdray.analysis run-notebooks``."""

import sys

from qdray.analysis.notebooks import main

sys.exit(main())
