<?xml version="1.0"?>
<!-- The messages PX4 v1.17 sends that pymavlink's development dialect (2.4.50) does not define, copied field
     for field from mavlink/mavlink message_definitions/v1.0/common.xml (same names, types, order, so the same
     CRC extras as PX4's generated headers).  Generated into _px4_extra.py with:
       python -m pymavlink.tools.mavgen -\-lang=Python3 -\-wire-protocol=2.0 -\-output=_px4_extra.py px4_extra.xml
     No include: dialect.py merges the result with pymavlink's development dialect. -->
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="MAV_EVENT_ERROR_REASON">
      <description>Reason for an event error response.</description>
      <entry value="0" name="MAV_EVENT_ERROR_REASON_UNAVAILABLE">
        <description>The requested event is not available (anymore).</description>
      </entry>
    </enum>
    <enum name="MAV_EVENT_CURRENT_SEQUENCE_FLAGS" bitmask="true">
      <description>Flags for CURRENT_EVENT_SEQUENCE.</description>
      <entry value="1" name="MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET">
        <description>A sequence reset has happened (e.g. vehicle reboot).</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="8" name="LINK_NODE_STATUS">
      <description>Status generated in each node in the communication chain and injected into MAVLink stream.</description>
      <field type="uint64_t" name="timestamp" units="ms">Timestamp (time since system boot).</field>
      <field type="uint8_t" name="tx_buf" units="%">Remaining free transmit buffer space</field>
      <field type="uint8_t" name="rx_buf" units="%">Remaining free receive buffer space</field>
      <field type="uint32_t" name="tx_rate" units="bytes/s">Transmit rate</field>
      <field type="uint32_t" name="rx_rate" units="bytes/s">Receive rate</field>
      <field type="uint16_t" name="rx_parse_err" units="bytes">Number of bytes that could not be parsed correctly.</field>
      <field type="uint16_t" name="tx_overflows" units="bytes">Transmit buffer overflows. This number wraps around as it reaches UINT16_MAX</field>
      <field type="uint16_t" name="rx_overflows" units="bytes">Receive buffer overflows. This number wraps around as it reaches UINT16_MAX</field>
      <field type="uint32_t" name="messages_sent">Messages sent</field>
      <field type="uint32_t" name="messages_received">Messages received (estimated from counting seq)</field>
      <field type="uint32_t" name="messages_lost">Messages lost (estimated from counting seq)</field>
    </message>
    <message id="380" name="TIME_ESTIMATE_TO_TARGET">
      <description>Time/duration estimates for various events and actions given the current vehicle state and position.</description>
      <field type="int32_t" name="safe_return" units="s">Estimated time to complete the vehicle's configured "safe return" action from its current position (e.g. RTL, Smart RTL, etc.). -1 indicates that the vehicle is landed, or that no time estimate available.</field>
      <field type="int32_t" name="land" units="s">Estimated time for vehicle to complete the LAND action from its current position. -1 indicates that the vehicle is landed, or that no time estimate available.</field>
      <field type="int32_t" name="mission_next_item" units="s" invalid="-1">Estimated time for reaching/completing the currently active mission item. -1 means no time estimate available.</field>
      <field type="int32_t" name="mission_end" units="s" invalid="-1">Estimated time for completing the current mission. -1 means no mission active and/or no estimate available.</field>
      <field type="int32_t" name="commanded_action" units="s" invalid="-1">Estimated time for completing the current commanded action (i.e. Go To, Takeoff, Land, etc.). -1 means no action active and/or no estimate available.</field>
    </message>
    <message id="410" name="EVENT">
      <description>Event message. Each new event from a particular component gets a new sequence number. The same message might be sent multiple times if (re-)requested. Most events are broadcast, some can be specific to a target component (as receivers keep track of the sequence for missed events, all events need to be broadcast. Thus we use destination_component instead of target_component).</description>
      <field type="uint8_t" name="destination_component">Component ID</field>
      <field type="uint8_t" name="destination_system">System ID</field>
      <field type="uint32_t" name="id">Event ID (as defined in the component metadata)</field>
      <field type="uint32_t" name="event_time_boot_ms" units="ms">Timestamp (time since system boot when the event happened).</field>
      <field type="uint16_t" name="sequence">Sequence number.</field>
      <field type="uint8_t" name="log_levels">Log levels: 4 bits MSB: internal (for logging purposes), 4 bits LSB: external. Levels: Emergency = 0, Alert = 1, Critical = 2, Error = 3, Warning = 4, Notice = 5, Info = 6, Debug = 7, Protocol = 8, Disabled = 9</field>
      <field type="uint8_t[40]" name="arguments">Arguments (depend on event ID).</field>
    </message>
    <message id="411" name="CURRENT_EVENT_SEQUENCE">
      <description>Regular broadcast for the current latest event sequence number for a component. This is used to check for dropped events.</description>
      <field type="uint16_t" name="sequence">Sequence number.</field>
      <field type="uint8_t" name="flags" enum="MAV_EVENT_CURRENT_SEQUENCE_FLAGS">Flag bitset.</field>
    </message>
    <message id="412" name="REQUEST_EVENT">
      <description>Request one or more events to be (re-)sent. If first_sequence==last_sequence, only a single event is requested. Note that first_sequence can be larger than last_sequence (because the sequence number can wrap). Each sequence will trigger an EVENT or EVENT_ERROR response.</description>
      <field type="uint8_t" name="target_system">System ID</field>
      <field type="uint8_t" name="target_component">Component ID</field>
      <field type="uint16_t" name="first_sequence">First sequence number of the requested event.</field>
      <field type="uint16_t" name="last_sequence">Last sequence number of the requested event.</field>
    </message>
    <message id="413" name="RESPONSE_EVENT_ERROR">
      <description>Response to a REQUEST_EVENT in case of an error (e.g. the event is not available anymore).</description>
      <field type="uint8_t" name="target_system">System ID</field>
      <field type="uint8_t" name="target_component">Component ID</field>
      <field type="uint16_t" name="sequence">Sequence number.</field>
      <field type="uint16_t" name="sequence_oldest_available">Oldest Sequence number that is still available after the sequence set in REQUEST_EVENT.</field>
      <field type="uint8_t" name="reason" enum="MAV_EVENT_ERROR_REASON">Error reason.</field>
    </message>
  </messages>
</mavlink>
