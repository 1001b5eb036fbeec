"""The MuJoCo scenes, imported as detumble_jax.scenes and installed as its package data
(detumble_jax.model.scene_path)."""
