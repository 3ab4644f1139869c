"""Dataset-side helpers: LeRobot's delta-window semantics vectorised over a whole dataset held in memory."""
