"""Data: the synthetic street world (scene, render, world) and the Occ3D loader (occ3d).

Submodules are imported on use; `osp_model.data.world` needs only numpy and Pillow.
"""
