"""The tasks' scene rules: parameters, layout, demonstrator waypoints and success metric.

* :mod:`~defgoal_sys.tasks.registry`: the task names and facts (arms, shared policies);
* :mod:`~defgoal_sys.tasks.retraction`, :mod:`~defgoal_sys.tasks.hand_retraction`,
  :mod:`~defgoal_sys.tasks.wrapping` (with :mod:`~defgoal_sys.tasks.coverage`): one
  task each;
* :mod:`~defgoal_sys.tasks.scenes`: each task's scene rules, picked by the scenario's task name.

These modules import only the scenario, the scene builders and numerical helpers: the
diagram, the episode runner and the data collection build on them, never the reverse
(``tests/test_layering.py``).
"""
