"""``python -m torch_msql COMMAND``: the same as ``torch-msql COMMAND``."""

import sys

from .cli import main

sys.exit(main())
