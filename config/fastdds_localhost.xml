<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile that keeps all DDS traffic on this machine: shared memory for
  user data, UDPv4 on 127.0.0.1 only for discovery, no built-in transports
  (which would listen on every interface), and 127.0.0.1 as the only peer.
  Use together with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, so that a missing
  profile still limits sends to loopback (fails closed).
  Deliberately no defaultUnicastLocatorList: it would move user data from SHM to UDP.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>local_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="localhost_only" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>local_shm</transport_id>
          <transport_id>loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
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
