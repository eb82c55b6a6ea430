<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for osp: shared-memory transport for large camera images between
  processes on one machine, with UDPv4 as the fallback for other hosts.

  Use it for every process of the graph (camera drivers / bag player and the node):
      export FASTDDS_DEFAULT_PROFILES_FILE=$(pwd)/config/fastdds_shm.xml
      export RMW_IMPLEMENTATION=rmw_fastrtps_cpp

  Why: 1600x900 rgb8 images at 12 Hz over the default UDP transport measured 41-52 ms median
  latency RELIABLE and lost most frames BEST_EFFORT; with this profile, 11 ms and no loss.
  The segment must hold a few images: 64 MB fits ~15 raw nuScenes frames.
  useBuiltinTransports=false replaces Fast DDS's default transports with exactly these two.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>osp_shm</transport_id>
        <type>SHM</type>
        <segment_size>67108864</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>osp_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="osp_shm_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>osp_shm</transport_id>
          <transport_id>osp_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
