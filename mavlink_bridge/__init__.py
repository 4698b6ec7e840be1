"""MAVLink layer and camera-stream wire format shared by visavoid and sim.

The MAVLink API (MAVLink 2 on pymavlink), small on purpose:

* :mod:`mavlink_bridge.px4` — PX4 modes (``px4.OFFBOARD``, ``px4.AUTO_LOITER``, ...),
  ``encode_custom_mode``/``mode_from_custom``, MAV_CMD / MAV_RESULT / flag constants.
* :mod:`mavlink_bridge.messages` — ``PositionTarget`` + ``encode_setpoint`` /
  ``decode_setpoint`` (PX4 type_mask rules, ``SetpointRejected``), and
  ``decode_state(msg)`` -> ``Heartbeat``, ``LocalPositionNed``, ``AttitudeQuaternion``,
  ``HighresImu``, ... (frozen dataclasses, SI units in field names).
* :mod:`mavlink_bridge.link` — ``MavUdp`` (``udpin:HOST:PORT`` / ``udpout:HOST:PORT``),
  ``SigningConfig`` + ``load_signing_key``, ``LinkMonitor``, ``wait_heartbeat``,
  ``CommandClient`` (arm / set_mode / start_offboard / hold with ack, retry, timeout),
  ``timesync_reply`` (responder) and ``TimesyncEstimator`` (requester).

Companion example::

    link = MavUdp("udpin:0.0.0.0:14540", source_system=1, source_component=191)
    hb = wait_heartbeat(link, 5.0)
    cmd = CommandClient(link, on_other=handle_state)
    link.send(encode_setpoint(PositionTarget(t_ms, velocity_m_s=(5, 0, 0),
                                             accel_m_s2=(0, 0, 0))))
    cmd.start_offboard()
"""
