"""``python -m hgac.train`` (and ``torchrun ... -m hgac.train``)."""

import sys

from hgac.train.command import cli

sys.exit(cli())
