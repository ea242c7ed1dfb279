"""Dissipative particle dynamics world: solvent, SDF walls, flow forcing and a magnetically driven rigid ABF.

Modules: ``units`` (DPD parameters from physical ones), ``simulation`` (the engine, assembled from named parts),
``kernels`` (Warp kernels), ``abf`` (helix shape and SDF), ``experiments`` (validation set-ups), ``loop``
(``DPDLoopWorld``, what the ROS sim node drives).
"""
