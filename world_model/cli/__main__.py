"""``python -m world_model.cli``: the ``lagnet`` command."""

import sys

from world_model.cli.commands import main

sys.exit(main())
