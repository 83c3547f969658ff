"""Goal, action and grasp-point services over Zenoh.

* :mod:`defgoal_sys.services.wire`: the ``defgoal/v1`` message format (encode, decode,
  validate), documented for other languages in ``services/README.md``;
* :mod:`defgoal_sys.services.keys`: key expressions and liveliness keys;
* :mod:`defgoal_sys.services.config`: json5 session configuration + overrides;
* :mod:`defgoal_sys.services.server`: :class:`ServiceServer` (queryables, tokens, workers);
* :mod:`defgoal_sys.services.client`: :class:`GoalClient`, :class:`ActionClient`,
  :class:`GraspClient` (the models of :mod:`defgoal_sys.models`, over Zenoh);
* ``python -m defgoal_sys.services``: the command line.

The services serve the pipelines of :mod:`defgoal_sys.nets.pipelines`. This package
depends on the core; no module outside it imports it or Zenoh.
"""
