"""The offline `osp` commands (osp_ros/cli.py runs them): replay, play, render, demo, bench,
load, nuscenes-to-bag, and the bag reading and writing they share (bag_io). The node never
imports this package; its runtime modules are the ones in osp_ros/ itself."""
