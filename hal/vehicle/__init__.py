"""The car: its single-track + Pacejka model (``model``), its steady drift (``equilibrium``) and its description
(``description``: the config's ``[vehicle]`` table). Used alike by the simulator, the estimator and the controller's
tools; knows nothing of the simulated world."""
