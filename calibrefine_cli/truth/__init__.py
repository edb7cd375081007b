"""Everything that knows the simulator's truth: locating the truth files beside a bag, associating detections
with truth objects, scoring stages and detectors against it, and truth labels for training.

Only the stage runners (`pipeline/`), the report and the CLI call it, after an algorithm has run; on a real bag
its scoring returns None. No algorithm module (`detect/`, `match/`, `geometry/`, `refine/`) imports it."""
