<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of pam_hybrid: data and discovery over UDPv4 on 127.0.0.1,
  none over Fast DDS's shared memory.

  Fast DDS's shared-memory transport stalls a process's threads when it opens a peer's port
  (333 ms, a third of its health-check timeout) and, after a peer was killed, for the full
  1 s timeout per dead port; docs/reliability.md ("DDS transport") has the figures. UDP on
  the loopback interface has no such wait.

  Use it together with the discovery range the project runs everything with:

    export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
    export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>

  Under LOCALHOST, rmw_fastrtps sets the transports itself (shared memory and UDPv4) and
  sends discovery to 127.0.0.1. This profile only chooses the locators the participant
  announces: UDPv4 on 127.0.0.1. Its shared-memory transport stays idle: nobody is told a
  shared-memory port to write to, so no port is opened or health-checked. A participant
  without the profile still talks to one with it (it announces both kinds; they write to
  it by UDP, it writes to them by shared memory).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="pam_hybrid_udp_localhost" is_default_profile="true">
      <rtps>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
