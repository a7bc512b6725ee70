# The MOPED graph (see launcher/dataflow.py for the schema). `moped launch` runs it; any value here can
# be overridden on its command line (--models, --camera, --seed, --matcher, --set section.key=value).
zenoh:
  listen: tcp/127.0.0.1:7450     # the launcher's router (rmw_zenohd has 7447); others connect here (0 = any free port)
  prefix: moped/
  shared_memory: buffers         # large messages between this machine's processes: buffers, zenoh or off (README)
  # credentials: graph.credentials  # user:password lines: only these users may join (README, Access)
models: null                     # a folder of model files; null = the embedded demo's cards
camera: null                     # ROS camera_info YAML; null = the demo's camera
config:                          # DetectorConfig overrides (common/detect/config.py holds the paper's defaults)
  seed: 0
nodes:
  - id: source
    outputs: [frames]
    queue_size: 4                # frames in flight; file inputs wait, a live camera drops
    queue_policy: backpressure
    timeout_s: 60                # a frame with no result this long is reported dropped
  - id: extraction
    replicas: 1
    inputs: {frames: source/frames}
    outputs: [features]
  - id: matching
    replicas: 1
    inputs: {features: extraction/features}
    outputs: [matches]
  - id: clustering
    inputs: {matches: matching/matches}
    outputs: [clusters]
  - id: coarse
    replicas: 2                  # RANSAC/LM workers of the coarse pass; `moped worker` attaches more
    timeout_s: 10                # a worker's clusters unanswered this long go to the other workers
    inputs: {clusters: clustering/clusters}
    outputs: [hypotheses]
  - id: merging
    inputs: {matches: matching/matches, hypotheses: coarse/hypotheses}
    outputs: [clusters]
  - id: fine
    replicas: 1
    timeout_s: 10
    inputs: {clusters: merging/clusters}
    outputs: [hypotheses]
  - id: filtering
    inputs: {matches: matching/matches, hypotheses: fine/hypotheses, frames: source/frames}  # frames: a plane's face
    outputs: [detections]
  - id: sink
    inputs: {detections: filtering/detections}
