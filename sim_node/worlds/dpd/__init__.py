"""Dissipative particle dynamics world: solvent, SDF walls, flow forcing and a magnetically driven rigid ABF.

Modules: ``units`` (DPD parameters from physical ones), ``parts`` (the named parts a simulation is assembled
from), ``plugins`` (what runs on a cadence), ``model`` (the engine's ``Model`` and ``State``), ``simulation``
(the engine), ``kernels``, ``membrane_kernels`` and ``pair_random`` (Warp), ``abf`` (helix shape and SDF),
``swimmer`` (solvent and one ABF), ``membrane`` and ``rbc_mesh`` (red cell membranes), ``config`` (the loop's
settings). The loop world is ``sim_node.worlds.dpd_loop``; the validation experiments are in ``bench/dpd``.
"""
