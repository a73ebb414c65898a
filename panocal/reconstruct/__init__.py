"""Reconstruction: correspondences across a checked rig, triangulation, point clouds.

* :mod:`panocal.reconstruct.matching`: panorama features, epipolar matching, multi-camera tracks;
* :mod:`panocal.reconstruct.pipeline`: one synchronised set of images to a measured point cloud;
* :mod:`panocal.reconstruct.export`: PLY with colour and uncertainty;
* :mod:`panocal.reconstruct.colmap`: the same as a ``pycolmap.Reconstruction``.
"""
