"""The benchmark: the drive model, its analysis, the controllers and the offline optimal-control bound.

Sub-packages by role: :mod:`ocp.model` (the equations, written once, and what is computed from them),
:mod:`ocp.analysis` (linearisation, PI tuning, trajectory figures), :mod:`ocp.control` (the cascades as
controllers, the NMPCs, the grid predictor), :mod:`ocp.optimal` (the NLP and the bounds) and
:mod:`ocp.runtime` (code generation, processes, atomic and checked storage, the cache folder).
"""
