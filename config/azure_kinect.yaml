# Parameters for the azure_kinect profile (ROS --params-file format), one entry per stage.
# Regenerate: grape-yield params --yaml --profile azure_kinect; descriptions: grape-yield params
/**:
  ros__parameters:
    profile: azure_kinect
    ingest:
      pair_tolerance_ms: 20.0
      live_settle_ms: 30.0
      live_commit_ahead: true
      live_reliable: false
    registration:
      apply_distortion: true
      reverse_search_px: 2
      cloud_color_reduction: 0
      occlusion_tolerance_m: 0.005
      driver_check_tolerance_m: 0.01
      driver_check_tolerance_rel: 0.02
      driver_check_max_in_front: 0.02
    depth_filter:
      confidence_threshold: 0.5
      max_depth_m: 0.0
      min_depth_m: 0.0
      ir_zero_confidence: 20.0
      ir_full_confidence: 180.0
      ir_reference_percentile: 95.0
      ir_zero_fraction: 0.06
      ir_full_fraction: 0.53
    peaks:
      min_persistence_mm: 1.0
      noise_ref_depth_m: 0.3
      smooth_px: 5
      method: convexity
      convex_sigma_radii: 0.2
      convex_min_sigma_px: 1.4
      convex_min_radius_px: 4.5
      convex_step_sigmas: 0.5
      convex_min_curvature: 0.3
      convex_max_curvature: 12.0
      convex_min_area: 0.08
      convex_min_area_occluded: 0.02
      convex_occluded_fraction: 0.35
      convex_occluder_radii: 0.5
      convex_min_evidence: 5.0
      convex_min_evidence_occluded: 2.5
      convex_evidence_min_ratio: 1.4
      convex_fragment_area: 0.04
      convex_fragment_neighbour_radii: 2.5
      convex_evidence_behind_radii: 1.0
      convex_max_area: 2.0
      convex_jump_radii: 0.5
      convex_jump_slope: 7.0
      convex_jump_sigmas: 4.0
      convex_noise_sigmas: 0.5
      convex_min_significance: 0.8
      convex_min_isotropy: 0.3
      convex_levels: 2
      ir_domes: true
      ir_min_response: 0.18
      ir_min_ncc: 0.6
      ir_max_residual: 0.22
      ir_min_valid: 0.85
      ir_max_behind: 0.3
      ir_search_radii: 0.6
      ir_min_radius_px: 4.0
      ir_small_radius: 0.7
      saturation_voids: true
      void_max_ratio: 0.8
      void_min_fill: 0.35
      void_confidence_quantile: 0.9
      merge_radii: 1.0
      max_peaks: 2000
    edges:
      min_edge_distance_px: 7.0
      min_edge_distance_mm: 0.0
      image_border_is_edge: true
      depth_jump_mm: 0.0
    autoencoder:
      enabled: false
      model_path: ''
      mad_factor: 2.0
      submap_radii: 1.4
      depth_range_radii: 2.86
      submap_px: 20
      depth_range_mm: 20.0
    yolo:
      model_path: ''
      conf_threshold: 0.25
      iou_threshold: 0.5
      max_detections: 3000
      provider: auto
      threads: 0
      precision: auto
      tile_overlap: 0.25
      max_upscale: 2.0
      near_depth_percentile: 5.0
      depth_range_factor: 1.5
      min_size_fraction: 0.6
    snapping:
      enabled: true
      alpha: 0.5
      iterations: 50
      max_travel_px: 15.0
      min_box_radius_mm: 2.0
      min_depth_fill: 0.3
      max_box_radius_mm: 16.0
    fusion:
      merge_radii: 0.6
      claim_radii: 1.0
      ray_claim_radii: 0.5
      ray_claim_front_radii: 3.0
      image_claim_radii: 0.5
      support_radii: 4.0
      patch_radii: 3.0
      patch_min_neighbours: 3
      patch_min_spread: 0.15
      knn_k: 3
      knn_max_radii: 8.0
      bunch_link_radii: 2.5
      background_behind_m: 0.1
    sizing:
      method: colour
      min_radius_px: 20.0
      search_lo: 0.5
      search_hi: 1.3
      rays: 48
      keep_rays: 0.5
      fit_centre_min_px: 12.0
      min_rays: 8
      shape: circle
      edge_outer_fraction: 0.5
      rescale_min_px: 12.0
      relative_floor: 0.05
      edge_floor_px: 1.0
      min_berries: 5
      with_hough: true
      hough_agree: 0.15
      hough_max_radius_px: 24.0
      hough_crop_radii: 2.0
      depth_fit_radii: 0.7
      depth_min_pixels: 12
      r_max_mm: 10.0
      grow_step_mm: 0.2
      grow_overlap: 0.5
      grow_shrink: 0.1
      grow_iterations: 60
      grow_start_mm: 4.0
    berry:
      prior_radius_mm: 7.0
    yield:
      berry_density_g_per_ml: 1.08
    views:
      enabled: true
      match_radii: 0.6
      max_rotation_deg: 15.0
      min_overlap: 0.45
      min_berries: 8
