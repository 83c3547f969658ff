"""Goal, action and grasp-point services over Zenoh.

* :mod:`defgoal_sys.services.wire`: the ``defgoal/v1`` message format (encode, decode,
  validate), documented for other languages in ``services/README.md``;
* :mod:`defgoal_sys.services.keys`: key expressions and liveliness keys;
* :mod:`defgoal_sys.services.config`: json5 session configuration + overrides;
* :mod:`defgoal_sys.services.server`: :class:`ServiceServer` (queryables, tokens, workers);
* :mod:`defgoal_sys.services.models`: :func:`load_pipelines` (checkpoints or untrained);
* ``python -m defgoal_sys.services``: the command line.

Clients live in :mod:`defgoal_sys.client`.
"""
