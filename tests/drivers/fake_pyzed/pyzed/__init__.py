"""A fake ``pyzed`` package for the driver tests only (put on sys.path by the tests). See ``pyzed.sl``."""
