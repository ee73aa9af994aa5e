<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of the loop's nodes in a real-time run (params/nodes.yaml,
  realtime.dds_transport: udp-loopback; the launcher sets FASTRTPS_DEFAULT_PROFILES_FILE to
  this file and ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT for them, since rmw_fastrtps
  replaces the transports of a profile by its own under LOCALHOST).

  UDPv4 on 127.0.0.1 only, no shared memory: with Fast DDS's shared-memory transport every
  participant that joins the domain (a `mhems policy load`, a `ros2 topic echo`) made the
  discovery thread of a loop node open the newcomer's port while holding the lock the node's
  writers need; the port's health check waits a third of its 1000 ms timeout, so the plant's
  or the EMS's next publish blocked for ~330 ms: 1-7 deadline misses at rtf 20 in about half
  of the joins (docs/EMULATION.md, "A participant joining mid-run"). Nothing leaves the host:
  the only interface is the loopback, the only initial peer 127.0.0.1, no multicast. The
  launcher's own participant in real time takes this profile too; every other participant of
  a run takes fastdds_loopback.xml (shared memory + the same UDP; mhems_ros.network).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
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
  <participant profile_name="mhems_loop" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>mhems_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <!-- a unicast metatraffic locator given: Fast DDS then adds no multicast one (a
             multicast receiver binds 239.255.0.1, not the loopback) -->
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
