# phenocli pipeline: learned stalk boxes only, written to OUT/detections.json (COCO).
name: detect
stages:
  - detect:
      weights: ""              # empty = the shipped weights/detector.pt
      rotate90: false          # detect on the image turned 90° clockwise, boxes mapped back
                               #   (for a detector trained on turned images: the shipped one is upright)
      mirror: false            # true: also detect on the mirrored image and fuse the two (2x the time)
      proposals: 200           # region proposals scored per frame; 0 = the weights file's own (1000)
      image_size: 0            # shorter image side inside the detector, px; 0 = the weights file's own (560)
      min_score: 0             # keep boxes scoring at least this; 0 = the weights file's own (0.6)
