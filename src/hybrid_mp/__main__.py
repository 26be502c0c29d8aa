import sys

from hybrid_mp.cli import main

sys.exit(main())
