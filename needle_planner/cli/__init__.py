"""Command-line interface ``needle-planner`` (one module per sub-command)."""
