rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    p2r_sim: '{"task": "drawer-open-v3", "mode": "stop_after", "params": {"k": 31},
      "seed": 10101, "camera": "corner3", "width": 128, "height": 128, "stride": 3,
      "max_steps": 150, "depth_encoding": "16UC1", "appearance": {}, "role": "rollout",
      "success": false, "ever_success": false, "env_return": 2.6566636021624483, "frames":
      51, "sim_version": "1", "hard": false, "fovy": null, "aim_at_object": true}'
  duration:
    nanoseconds: 1875000000
  files:
  - duration:
      nanoseconds: 1875000000
    message_count: 555
    path: rollout_001.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000
  message_count: 555
  relative_file_paths:
  - rollout_001.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 51
    topic_metadata:
      name: /camera/color/image_raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 51
    topic_metadata:
      name: /camera/depth/image_raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 51
    topic_metadata:
      name: /camera/color/camera_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CameraInfo
      type_description_hash: 
        RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275
  - message_count: 51
    topic_metadata:
      name: /camera/agent_mask
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 150
    topic_metadata:
      name: /sim/reward
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float32
      type_description_hash: 
        RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2
  - message_count: 150
    topic_metadata:
      name: /sim/success
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Bool
      type_description_hash: 
        RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9
  - message_count: 51
    topic_metadata:
      name: /sim/object_points
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/PointCloud2
      type_description_hash: 
        RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5
  version: 9
