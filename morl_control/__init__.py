"""MORL-NFQ control of the deep-drawing press: pure learning core plus thin ROS 2 adapters."""
import os

# MKL's conditional numerical reproducibility mode, before torch's first BLAS call: without it MKL's
# default code path on some CPUs (AMD EPYC, AVX2) gives GEMM results that depend on the operands' memory
# alignment, and a learner trained in a batch would differ from the same learner trained alone
# (docs/decisions/learner.md, L5). A value the caller sets is kept.
os.environ.setdefault("MKL_CBWR", "AUTO")
