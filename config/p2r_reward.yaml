# Parameters of the p2r_reward node (defaults). Every name is documented in msg_docs/parameters.md.
# Use: ros2 run p2r_ros reward_node --ros-args --params-file p2r_reward.yaml
#      p2r-rescore --config p2r_reward.yaml ...   (the scorer part applies offline too)
p2r_reward:
  ros__parameters:
    # --- reward pipeline (also read by p2r-rescore / p2r-demo --config)
    grid_size: 20
    tracker: "lk"
    matcher: "ncc"
    alignment: "auto"
    reward: "goal_distance"
    point_dims: "auto"
    use_agent_mask: true
    agent_mask_dilate_px: 2
    min_motion_px: 2.0
    min_motion_fraction: 0.25
    agent_heuristic_fraction: 0.2
    lk_window_px: 9
    lk_levels: 2
    lk_fb_threshold_px: 1.0
    match_patch_px: 15
    match_search_px: 6
    ransac_threshold_m: 0.03
    ransac_threshold_px: 6.0
    min_depth_m: 0.05
    max_depth_m: 10.0
    max_episode_frames: 5000
    sinkhorn_epsilon: 0.05
    device: "auto"
    dinov2_arch: "vits14"
    dinov2_checkpoint: ""
    cotracker_repo: ""
    cotracker_checkpoint: ""
    # --- node only
    demo_path: ""
    demo_color_topic: "/camera/color/image_raw"
    demo_depth_topic: "/camera/depth/image_raw"
    demo_camera_info_topic: "/camera/color/camera_info"
    demo_agent_mask_topic: "/camera/agent_mask"
    use_depth: true
    use_agent_mask_topic: true
    sync_tolerance_s: 0.02
    sync_timeout_s: 0.5
    max_frame_age_s: 1.0
    frame_queue_size: 2
    publish_debug_image: false
    diagnostics_period_s: 1.0
