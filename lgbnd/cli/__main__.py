import sys

from lgbnd.cli import main

sys.exit(main())
