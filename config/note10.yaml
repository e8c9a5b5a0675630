# Parameters for the note10 profile (ROS --params-file format), one entry per stage.
# Regenerate: grape-yield params --yaml --profile note10; descriptions: grape-yield params
/**:
  ros__parameters:
    profile: note10
    ingest:
      pair_tolerance_ms: 20.0
      live_settle_ms: 30.0
    registration:
      apply_distortion: true
      reverse_search_px: 2
      cloud_color_reduction: 0
      occlusion_tolerance_m: 0.005
    depth_filter:
      confidence_threshold: 0.5
      max_depth_m: 0.0
      min_depth_m: 0.0
      ir_zero_confidence: 20.0
      ir_full_confidence: 180.0
    peaks:
      min_persistence_mm: 1.0
      noise_ref_depth_m: 0.3
      smooth_px: 5
      max_peaks: 2000
    edges:
      min_edge_distance_px: 7.0
      min_edge_distance_mm: 0.0
      image_border_is_edge: true
      depth_jump_mm: 0.0
    autoencoder:
      enabled: true
      model_path: ''
      mad_factor: 2.0
      submap_px: 20
      depth_range_mm: 20.0
    berry:
      prior_radius_mm: 7.0
    yield:
      berry_density_g_per_ml: 1.08
