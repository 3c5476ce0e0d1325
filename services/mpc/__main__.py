import sys

from services.mpc.service import main

sys.exit(main())
