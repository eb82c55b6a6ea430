"""The offline `osp` commands (osp_ros/cli.py runs them): replay, play, render, demo, bench,
load, nuscenes-to-bag. The node never imports this package; its runtime modules are the ones in
osp_ros/ itself (bag reading and writing, shared with msg_fixtures, is osp_ros/bag_io.py)."""
