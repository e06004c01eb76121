"""``python -m simfuse``: the ``simfuse`` command-line tool (:mod:`simfuse.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
