"""`python -m vcrl`: the command line (vcrl.cli)."""

import sys

from vcrl.cli import main

sys.exit(main())
