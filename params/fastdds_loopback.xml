<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS (2.14, the version the ros-jazzy wheels ship) profile of every participant of a run
  that has no other (mhems_ros.network, MHEMS_NETWORK=loopback, the default): the launcher's own
  participant in lockstep, the nodes of a lockstep run, the clients of `mhems policy load` and
  `mhems bag pause|resume`, a recorder or bag player started by hand or by `mhems bag play`.
  The launcher sets FASTRTPS_DEFAULT_PROFILES_FILE (and FASTDDS_DEFAULT_PROFILES_FILE, the name
  of Fast DDS 3) to this file and ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT: under LOCALHOST
  rmw_fastrtps puts its own transports in place of a profile's, and those bind UDP on 0.0.0.0
  and on every interface's address, where a host on the same network reaches them.

  Shared memory (not a socket: nothing on a network reaches it) and UDPv4 on 127.0.0.1 only;
  discovery by unicast to 127.0.0.1, no multicast (a multicast receiver binds the group
  address, 239.255.0.1, and joins it on an interface). The same transports rmw_fastrtps uses
  under LOCALHOST, on the loopback only. A real-time run's loop nodes take
  fastdds_udp_loopback.xml instead (no shared memory, docs/EMULATION.md, "A participant joining
  mid-run"); the two interoperate over UDP.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>mhems_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>mhems_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <!-- the initial peer is probed on the ports of participant ids 0..31 (Fast DDS: 0..3),
           as rmw_fastrtps does for LOCALHOST: two runs in one domain have more than four -->
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="mhems_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>mhems_shm</transport_id>
        <transport_id>mhems_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <!-- a unicast metatraffic locator given: Fast DDS then adds no multicast one -->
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
