"""Reference-tracking performance boosting (rPB) for the AFE drive, paper Section 3.

``ren`` (M_2, a contracting REN), ``mlp`` (M_inf, a bounded MLP), ``imc`` (the
IMC loop in torch, batched, for training), ``train`` (BPTT, ``afe train``),
``checkpoint`` (safetensors files), ``export`` (the controller rebuilt in
CasADi, a controller of the closed-loop driver: ``RpbController``). The shipped controller is
``checkpoints/paper.safetensors``.
"""
