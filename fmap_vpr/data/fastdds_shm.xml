<?xml version="1.0" encoding="UTF-8"?>
<!--
  fmap_vpr Fast DDS profile: shared memory large enough for whole camera images.

  Fast DDS' built-in shared-memory transport uses 0.5 MB segments, smaller than one
  640x360 rgb8 frame (691 200 bytes), so such frames fall back to fragmented UDP and a
  best-effort (sensor-data QoS) stream loses many of them between processes. This profile
  replaces the built-in transports with a 32 MB shared-memory segment plus UDPv4 (for
  other hosts and for anything SHM cannot reach) and makes it the default participant
  profile, so every node of a process that loads it uses it.

  Use it in every process of the image path (camera driver, bag player, our nodes):
    export FASTDDS_DEFAULT_PROFILES_FILE=<share/fmap_vpr/config>/fastdds_shm.xml
    export FASTRTPS_DEFAULT_PROFILES_FILE=$FASTDDS_DEFAULT_PROFILES_FILE   # Fast DDS 2.x
  Our own nodes do this themselves (fmap_vpr.ros.dds.apply_shm_profile) unless one of
  these variables is already set. Both ends need a big enough segment: the publisher's
  segment holds the samples, the subscriber maps it.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>fmap_vpr_shm</transport_id>
        <type>SHM</type>
        <!-- 32 MiB: dozens of 640x360 rgb8 frames, several 1920x1080 ones -->
        <segment_size>33554432</segment_size>
        <!-- one message may be a whole frame: no SHM fragmentation below this size -->
        <maxMessageSize>33554432</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>fmap_vpr_udpv4</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="fmap_vpr_shm_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>fmap_vpr_shm</transport_id>
          <transport_id>fmap_vpr_udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
