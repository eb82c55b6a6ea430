# A 40 x 40 m region around the ego at 0.8 m: 50 x 50 x 8 = 20,000 PoIs (the standard grid
# mode, so points no camera sees are counted but not predicted). Every other parameter keeps
# its default (config/osp.params.yaml). `osp bench` table 7 replays the fixture with it:
#   osp replay msg_fixtures/drive_small out/region_40m --params config/region_40m.params.yaml
/**:
  ros__parameters:
    pois:
      mode: grid
      range: [-20.2, -20.2, -1.2, 19.8, 19.8, 5.2]
      voxel_size: 0.8
