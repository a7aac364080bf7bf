import sys

from hynn.cli import main

sys.exit(main())
