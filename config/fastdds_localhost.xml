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
      <!-- Room for several full-resolution images in flight (the default 512 KiB drops some). -->
      <segment_size>4194304</segment_size>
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
  <!-- A reliable sample lost on the way is only repaired at the writer's next heartbeat, and
       in-order delivery holds every later sample of that topic until then: 100 ms, not 3 s. -->
  <data_writer profile_name="ccnext_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
