"""Runtime shared by every service process: Zenoh configuration and the service shell."""
