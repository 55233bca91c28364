# The full paper benchmark (`make paper`): the ten benchmark worlds at full scale, every method,
# clean and +noise. Sized for 2 CPU cores in about 2.5 hours: 320x240 renders, ALIKED 1024 keypoints
# with faiss MNN (+ratio test) for every method, VLAD-32 global descriptors.
datadir: data/paper
report_name: paper
worlds: [home-0, home-1, home-2, home-3, home-4, commercial-0, commercial-1, commercial-2, commercial-3, commercial-4]
conditions: [clean, noise]
methods:
  ravel: fast
  ravel-factor: fast+loop-factor
  top2: fast+top2
  top5: fast+top5
  topk-ann: fast+topk-ann
  no-msf: fast+no-msf
  no-msf-avp: fast+no-msf-avp
  hloc: fast+hloc
sim:
  width: 320
  height: 240
  scale: 1.0
  streams: 3
  stream_frames: 200
build:
  export:
    enabled: false
