"""Reference-tracking performance boosting (rPB) for the AFE drive, paper Section 3.

``ren`` (M_2, a contracting REN), ``mlp`` (M_inf, a bounded MLP), ``imc`` (the
IMC loop in torch, batched, for training), ``train`` (BPTT, ``afe train``),
``checkpoint`` (safetensors files), ``export`` (the controller rebuilt in
CasADi and run on the benchmark: ``run_rpb``). The shipped controller is
``checkpoints/paper.safetensors``.
"""
