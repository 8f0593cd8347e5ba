<?xml version="1.0" encoding="UTF-8" ?>
<!-- What a user without a tuned profile has, kept on this machine: UDPv4 restricted to 127.0.0.1
     and shared memory with Fast DDS's default settings (512 KiB segments). Nothing else is set:
     no segment size, no heartbeat period, no history or buffer tuning. Used only by
     test/ros/test_default_transports.py. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udp_loopback_only</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>shm_defaults</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="default_transports_localhost" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>udp_loopback_only</transport_id>
        <transport_id>shm_defaults</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
