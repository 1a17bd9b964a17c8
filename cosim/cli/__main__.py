"""`python -m cosim.cli COMMAND [flags]`: the same as the console command `i80-cosim`."""

import sys

from cosim.cli import main

sys.exit(main())
