"""`python -m agent_fw`: run one agent process (same as `eciton agent`)."""

import sys

from agent_fw.main import main

sys.exit(main())
