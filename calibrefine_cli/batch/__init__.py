"""Many bags at once: inputs, the schedule on worker processes, the summary files."""
