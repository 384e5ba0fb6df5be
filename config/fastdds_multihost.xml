<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of cvdsfm_ros for a graph split over several hosts (front ends on the
  vehicles, the mapper on a ground station).
  - UDPv4 on every interface, no shared memory (hosts share none; on one machine this also
    keeps the traffic on the network path it will take between machines);
  - messages larger than a UDP datagram are fragmented by DDS (features and matches cross
    hosts; images need not), so the bag player's limit stays the project's 16 MiB;
  - discovery by unicast to the peers in ROS_STATIC_PEERS (semicolon-separated addresses of
    the other hosts), which also works with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, so no
    multicast is sent anywhere;
  - a lease of 30 s: a host whose link drops for less than that is not forgotten, and what
    its writers published meanwhile is resent from their history when the link is back (the
    front ends keep 100 features, 1000 matches, 200 priors); a host gone longer is forgotten,
    and what it published while away is lost to the others;
  - each participant announces itself every 3 s (Fast DDS' default; a new participant still
    announces at once, five times 0.1 s apart): every announcement goes to every peer, and at
    0.5 s they were most of what crossed the link (a vehicle host with two nodes sent 280 KiB/s
    while idle, 50 KiB/s at 3 s).
  Use: FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_multihost.xml ROS_STATIC_PEERS=10.0.0.2
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cvdsfm_udp</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="cvdsfm_multihost_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>cvdsfm_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <leaseDuration>
              <sec>30</sec>
            </leaseDuration>
            <leaseAnnouncement>
              <sec>3</sec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
