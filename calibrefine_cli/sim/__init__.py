"""A physically consistent roadside intersection simulator that writes real bags with exact truth."""
