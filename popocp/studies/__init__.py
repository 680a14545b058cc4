"""Studies of many problems: the parallel engine (:mod:`~popocp.studies.executor`), the cases of a sweep
(:mod:`~popocp.studies.cases`), what a worker runs for a case (:mod:`~popocp.studies.tasks`) and the sweep
itself (:mod:`~popocp.studies.sweep`)."""
