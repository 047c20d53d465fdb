"""PS³-style synthetic pairs: procedural street scenes, HALO sweeps, the rare-class object bank,
scene filters, the pyramid diffusion generator and the SemanticKITTI dataset writer.

Public API: :func:`generate_pair` (scene ``index`` of ``seed`` -> :class:`ScenePair`)."""

from models.synthesis.pairs import ScenePair, generate_pair, scene_seed_sequence

__all__ = ["ScenePair", "generate_pair", "scene_seed_sequence"]
