"""Real device drivers; each imports ``hal`` only and is found through ``hal.registry``."""
