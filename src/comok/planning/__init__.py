"""Planning: the task planner (sentence -> stages); motion generation arrives with issue 6."""
