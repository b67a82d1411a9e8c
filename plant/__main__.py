"""`python -m plant`: run the plant process (the launcher starts it; see plant.process)."""

import sys

from plant.process import main

sys.exit(main())
