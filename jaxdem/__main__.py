import sys

from jaxdem.cli import main

sys.exit(main())
