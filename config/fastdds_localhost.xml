<?xml version="1.0" encoding="UTF-8" ?>
<!-- Keeps every DDS participant of this project on this machine: the only transports are
     UDPv4 bound to the loopback address and shared memory; the builtin transports are off. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>ccnext_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>ccnext_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="ccnext_localhost" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>ccnext_udp_loopback</transport_id>
        <transport_id>ccnext_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
