"""``python -m uwbench.bench.cli``: the same as the ``uwbench`` command."""

import sys

from uwbench.bench.cli.parser import main

sys.exit(main())
