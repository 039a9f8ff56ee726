<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of pam_hybrid: UDPv4 on 127.0.0.1 only, no shared memory.

  Fast DDS's shared-memory transport stalls a process's publishing thread when it opens a
  reader's port (333 ms, a third of its health-check timeout) and, after a peer was killed,
  for the full 1 s timeout per dead port; docs/reliability.md ("DDS transport") has the
  figures. UDP on the loopback interface has no such wait.

  Use it with the discovery range that lets the profile decide (ROS_AUTOMATIC_DISCOVERY_RANGE
  =LOCALHOST makes rmw_fastrtps add its own shared-memory transport back):

    export ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT
    export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>

  Discovery stays on this machine: participants announce themselves by unicast to
  127.0.0.1 (participant ids 0-31 of the domain), no multicast.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>pam_hybrid_udp_localhost</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <!-- as many participants per domain as rmw_fastrtps allows with LOCALHOST -->
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="pam_hybrid_udp_localhost" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>pam_hybrid_udp_localhost</transport_id>
        </userTransports>
        <builtin>
          <!-- a unicast locator of its own also keeps Fast DDS from adding multicast -->
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
