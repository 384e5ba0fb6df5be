"""Thin ROS 2 nodes over the core: parameters, QoS, message conversion and TF only.

A node is one process among several on the machine (the graph runs four), so the BLAS and
OpenMP thread pools of numpy and GTSAM default to one thread per node: pools sized for every
core in every process oversubscribe the CPUs, and their spinning threads cost more than they
give (measured on the `small` world at 1x on 2 cores: the feature_matcher's CPU time 40 s ->
25 s, latency to first pose p50 9.7 s -> 3.6 s). These are defaults, set before numpy loads:
a value in the environment wins.
"""

import os

for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')
