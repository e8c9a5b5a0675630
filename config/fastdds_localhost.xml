<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of grape_yield_ros: keep every participant on this machine.

  - UDPv4 only on 127.0.0.1 (interfaceWhiteList): no socket binds, and no datagram leaves by, any other
    interface; discovery multicast is also restricted to loopback.
  - Shared memory with a 32 MiB segment: the default (512 KiB) makes 640x480 depth/colour frames
    fall back to fragmented UDP with 100+ ms latency.
  - useBuiltinTransports=false: Fast DDS adds none of its default transports (UDP on all interfaces).

  It is the default participant profile, so it applies to every rclpy/rclcpp participant of a process
  that has FASTDDS_DEFAULT_PROFILES_FILE pointing here (see grape_yield_ros.ros.dds.loopback_env).
  Use together with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (no multicast metatraffic, peers 127.0.0.1).
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>grape_yield_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>grape_yield_shm_32mb</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="grape_yield_localhost" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>grape_yield_shm_32mb</transport_id>
          <transport_id>grape_yield_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
