"""The shared layer of vislam: SE(3) maths, the stereo camera and the datasets."""
