"""defgoal_sys: learning deformable-object goal shapes from demonstrations (DefGoalNet)
and servoing to them (DeformerNet) in Drake, with Zenoh services and MeshCat inspection."""

__version__ = "0.1.0"
