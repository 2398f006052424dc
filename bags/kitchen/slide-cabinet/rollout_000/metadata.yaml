rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    p2r_sim: '{"env": "kitchen", "task": "slide-cabinet", "mode": "expert", "params":
      {}, "seed": 10100, "camera": "front", "width": 96, "height": 96, "stride": 4,
      "max_steps": 280, "depth_encoding": "16UC1", "appearance": {}, "role": "rollout",
      "success": true, "ever_success": true, "env_return": -0.27669679838670874, "frames":
      71, "sim_version": "2", "observation_dim": 59, "action_dim": 9, "hard": false,
      "fovy": null, "aim_at_object": true, "agent_mask": true, "video": null, "bodies":
      ["world", "", "panda0_link0", "panda0_link1", "panda0_link2", "panda0_link3",
      "panda0_link4", "panda0_link5", "panda0_link6", "panda0_link7", "panda0_leftfinger",
      "panda0_rightfinger", "desk", "counters1", "counters", "oven", "ovenroot", "knob
      1", "Burner 1", "knob 2", "Burner 2", "knob 3", "Burner 3", "knob 4", "Burner
      4", "hoodroot", "lightswitchbaseroot", "lightswitchroot", "lightblock_hinge",
      "backwall", "wallroot", "wall2", "slidecabinet", "slide", "slidelink", "hingecabinet",
      "hingecab", "hingeleftdoor", "hingerightdoor", "microwave", "microroot", "microdoorroot",
      "kettle", "kettleroot"], "agent_bodies": [2, 3, 4, 5, 6, 7, 8, 9, 10, 11], "task_bodies":
      [17, 18, 19, 20, 21, 22, 23, 24, 27, 28, 34, 37, 38, 41, 43], "moved_bodies":
      [34], "body_motion_m": {"17": 1e-05, "18": 0.0, "19": 0.0, "20": 0.0, "21":
      0.0, "22": 0.0, "23": 0.0, "24": 0.0, "27": 0.0, "28": 0.0, "34": 0.15837, "37":
      0.0, "38": 0.0, "41": 0.0, "43": 0.00052}}'
  duration:
    nanoseconds: 22400000000
  files:
  - duration:
      nanoseconds: 22400000000
    message_count: 1619
    path: rollout_000.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000
  message_count: 1619
  relative_file_paths:
  - rollout_000.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 71
    topic_metadata:
      name: /camera/color/image_raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 71
    topic_metadata:
      name: /camera/depth/image_raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 71
    topic_metadata:
      name: /camera/color/camera_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CameraInfo
      type_description_hash: 
        RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275
  - message_count: 71
    topic_metadata:
      name: /camera/agent_mask
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 280
    topic_metadata:
      name: /sim/reward
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float32
      type_description_hash: 
        RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2
  - message_count: 280
    topic_metadata:
      name: /sim/success
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Bool
      type_description_hash: 
        RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9
  - message_count: 71
    topic_metadata:
      name: /sim/object_points
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/PointCloud2
      type_description_hash: 
        RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5
  - message_count: 71
    topic_metadata:
      name: /sim/segmentation
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Image
      type_description_hash: 
        RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
  - message_count: 71
    topic_metadata:
      name: /sim/body_poses
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseArray
      type_description_hash: 
        RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0
  - message_count: 1
    topic_metadata:
      name: /tf_static
      offered_qos_profiles: []
      serialization_format: cdr
      type: tf2_msgs/msg/TFMessage
      type_description_hash: 
        RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087
  - message_count: 280
    topic_metadata:
      name: /sim/action
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float32MultiArray
      type_description_hash: 
        RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0
  - message_count: 281
    topic_metadata:
      name: /sim/observation
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float32MultiArray
      type_description_hash: 
        RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0
  version: 9
