import sys

from services.ros2_adapter.service import main

sys.exit(main())
