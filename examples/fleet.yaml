# uavsched daemon config: `uavsched run --config examples/fleet.yaml`; `uavsched mock --config
# examples/fleet.yaml` starts exactly these vehicles, on these ports, at this time_scale.
# Every field can be overridden from the environment: UAVSCHED_<FIELD>, nested with "__",
# e.g. UAVSCHED_MQTT__PASSWORD=..., UAVSCHED_TIME_SCALE=10. Relative paths are relative to this file.
fleet_id: demo
origin: {lat_deg: 47.379752869, lon_deg: 8.519109348, alt_m: 488.0}   # south-west corner of the area
area: {width_m: 4000.0, height_m: 4000.0}
vehicles:
  # Both on one port: the daemon listens (udpin), each vehicle sends to it. PX4 SITL instance i
  # talks to udp port 14540+i instead: give each vehicle its own url then. `mock --config` starts
  # vehicle i, named as here, at station i modulo the stations.
  - {id: uav1, url: "udpin://127.0.0.1:14540", system_id: 1}
  - {id: uav2, url: "udpin://127.0.0.1:14540", system_id: 2}
stations:
  - {id: depot, lat_deg: 47.397742, lon_deg: 8.545594, pads: 2, charge_power_w: 400.0}   # PX4 SITL home
mqtt:
  url: "mqtt://127.0.0.1:1883"   # `uavsched broker` (trying), `mosquitto -c examples/mosquitto/dev.conf`
  # A broker that enforces who may do what: examples/mosquitto/, docs/operations.md.
  # username: uavsched-demo
  # password_file: mqtt-password.txt          # or UAVSCHED_MQTT__PASSWORD
  # url: "mqtts://broker.example.org:8884"    # TLS; with the broker's CA and a client certificate:
  # ca_file: ca.crt
  # cert_file: uavsched-demo.crt
  # key_file: uavsched-demo.key                # mode 0600
  # client_id: ...                             # default: derived from the password or key
# The shipped policy (the default when this line is left out): the distilled allocator flying its
# legs with the shipped AH-SMDP checkpoint's micro level. Or another registry name (`greedy`,
# `pretrained`, ...: `uavsched simulate --help` lists them), NAME:key=value options, or a
# checkpoint directory (docs/daemon.md, "The policy").
policy: distilled:micro=pretrained
store_path: uavsched.db
time_scale: 1.0          # mission seconds per wall second: 1 for real vehicles; `mock --config` flies at it
thresholds:
  battery_critical_pct: 15.0
  heartbeat_timeout_s: 3.0
