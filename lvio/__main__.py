import sys

from lvio.cli import main

sys.exit(main())
