rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 20144000000
  files:
  - duration:
      nanoseconds: 20144000000
    message_count: 10073
    path: demo_005.mcap
    starting_time:
      nanoseconds_since_epoch: 1797944666321274112
  message_count: 10073
  relative_file_paths:
  - demo_005.mcap
  ros_distro: jazzy
  starting_time:
    nanoseconds_since_epoch: 1797944666321274112
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 10073
    topic_metadata:
      name: /joint_states
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 2000
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  version: 9
