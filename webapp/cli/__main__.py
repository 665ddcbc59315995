"""`python -m webapp.cli`, the same as the `sopra` console script."""

import sys

from webapp.cli.main import main

sys.exit(main())
