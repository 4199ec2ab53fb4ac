import sys

from hew.cli import main

sys.exit(main())
