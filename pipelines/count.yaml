# phenocli pipeline: stalks per frame, per metre of row and per plot.
# The width pipeline's stages and settings: the count places each stalk by its views measured in
# full and at its depth at the set height, so `phenocli count` and `phenocli width` report the same
# counts (widths come with them; `measure_width: false` skips them, for counts that then differ a little).
name: count
description: stereo disparity, learned stalk boxes and masks, stalk positions, counts per frame, per metre and per plot
stages:
  - disparity:
      num_disparities: 224
  - detect:                 # skipped when --detections gives boxes
      weights: ""              # empty = the shipped weights/detector.pt (or --detector FILE)
      rotate90: false          # detect on the image turned 90° clockwise (the paper's option)
                               #   (for a detector trained on turned images: the shipped one is upright)
      mirror: false            # true: also detect on the mirrored image and fuse the two (2x the time)
      proposals: 200           # region proposals scored per frame; 0 = the weights file's own (1000)
      image_size: 0            # shorter image side inside the detector, px; 0 = the weights file's own (560)
  - segment:                # masks for boxes that have none
      weights: ""              # empty = the shipped weights/segmenter.pt (or --segmenter FILE)
  - width:                  # as in pipelines/width.yaml
      height_cm: 30.48         # measure this far above the ground plane found in the disparity
      height_tol_cm: 2.5       # band of mask rows used: height_cm ± this
      method: tangent          # tangent = viewing-ray diameter (corrects off-axis widening); paper = px·Z/f
      max_axis_angle_deg: 30   # drop ellipse minor axes steeper than this from horizontal
      min_score: 0.95          # widths of boxes scoring below this are left out (status low_score); still counted
  - count:
      merge_tol_m: 0.03        # views of one stalk in overlapping frames agree this closely along the row
      merge_depth_tol_m: 0.08  # ... and in depth
      same_frame_tol_m: 0      # > 0: two boxes of one frame closer than this along the row (and 1 cm in depth) are
                               # one stalk, for a detector that boxes a stalk twice (0.005 suited the one before)
