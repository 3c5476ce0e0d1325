import sys

from services.odom_bridge.service import main

sys.exit(main())
