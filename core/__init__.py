"""The shared layer of vislam: SE(3) maths, the stereo camera and the datasets."""

import os

# The filters do many small dense products: on 2 cores, BLAS threads cost far more than they give
# (03.npz full SLAM: 2 s single-threaded, 69 s with 2 threads). Set before numpy is imported;
# an explicit OPENBLAS_NUM_THREADS in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
