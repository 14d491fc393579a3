"""``python -m snnstudy.bench``: the benchmark's command (it lives in :mod:`snnstudy.model.bench`)."""

import sys

from snnstudy.model.bench import main

if __name__ == "__main__":
    sys.exit(main())
