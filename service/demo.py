"""Run the service demo: ``python service/demo.py [--out demo_plan.png] [--budget S]`` (see lgbnd_service.demo)."""

import sys

from lgbnd_service.demo import main

if __name__ == "__main__":
    sys.exit(main())
