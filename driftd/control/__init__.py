"""Control: planner, PID loops, modes and the safety supervisor."""
