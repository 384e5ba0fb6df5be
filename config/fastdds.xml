<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of cvdsfm_ros for large images on one host.
  - shared memory with 64 MiB segments carries multi-megabyte images without fragmentation;
  - UDPv4 only on the loopback interface, so no traffic leaves the machine;
  - a 0.5 s lease announcement makes late-joining subscribers discover publishers quickly;
  - reliable writers send a heartbeat every 0.1 s (the default is 3 s): a sample a reader has
    missed, as happens while a new connection comes up, is repaired within 0.1 s instead of
    holding every later sample on that topic for up to 3 s.
  `cvdsfm launch` and the tests set FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the user
  has set it already.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cvdsfm_shm</transport_id>
        <type>SHM</type>
        <segment_size>67108864</segment_size>
        <maxMessageSize>16777216</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>cvdsfm_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="cvdsfm_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>cvdsfm_shm</transport_id>
          <transport_id>cvdsfm_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <leaseDuration>
              <sec>10</sec>
            </leaseDuration>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>500000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>

    <data_writer profile_name="cvdsfm_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
