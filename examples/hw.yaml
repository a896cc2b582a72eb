# Hardware config for `--backend mycobot --config examples/hw.yaml` and `ttnpb hw check`.
# Every key is optional (the values shown are the defaults); an unknown key or a bad value is an error
# that names the field. Set-up, taring, orientation and unit calibration: docs/hardware.md.
# The safety limits (force, depth, sensor age, step overrun, lift-off distance) are the run's
# `safety:` section of the wipe config (--wipe-config); the watchdog uses the same values.

control_period: 0.2         # [s] 5 Hz, as in the paper

robot:                      # myCobot 280 through pymycobot (MyCobot280)
  variant: m5               # m5: /dev/ttyUSB0 at 115200 baud (base firmware "Transponder -> USB UART")
                            # pi: /dev/ttyAMA0 at 1000000 baud
  port: null                # serial device; null: the variant's default (e.g. /dev/ttyACM0, COM3)
  baudrate: null            # [baud]; null: the variant's default
  serial_timeout: 0.05      # [s] pyserial per-byte timeout
  speed: 50                 # pymycobot speed (1..100) of the joint targets streamed every step
  move_speed: 20            # ... of the slow move to each trial's start pose
  lift_speed: 80            # ... of a safety lift-off
  read_rate: 20.0           # [Hz] background get_angles() rate (firmware limit about 50 Hz)
  max_read_age: 0.3         # [s] newest good joint reading older than this: the watchdog stops the arm
  tool_offset: null         # [mm] flange to the skin's surface along the flange z axis; null: 35 mm
  start_tolerance: 2.0      # [deg] every joint this close to its target ends the start move
  start_timeout: 15.0       # [s] longest wait for the start move
  settle_time: 0.5          # [s] pause after the start move before taring

skin:                       # uSkin 4 x 6 through xela_server's WebSocket
  host: 127.0.0.1           # machine running xela_server
  port: 5000                # its WebSocket port (xServ.ini)
  sensor_id: 1              # which sensor of the stream (the integer keys of each message)
  rotation: 0               # quarter turns, the same as `rotation` in xServ.ini (0..3)
  axis_signs: [1, 1, 1]     # flip an axis after the rotation if the orientation check says so
  gain: 1.0                 # [sensor unit / raw count]; 1: the paper's units (raw counts - baseline)
  units_per_newton: 960.0   # [sensor unit / N] normal force per taxel; calibrate with a known weight
  max_taxel_newton: 3.0     # [N] vendor limit per taxel; enforced as max_taxel_newton * units_per_newton
  tare_duration: 2.0        # [s] no-contact frames averaged into the baseline (again at every trial)
  min_tare_frames: 10       # fewer frames than this while taring is an error
  connect_timeout: 3.0      # [s] for the WebSocket handshake and the first frame
  reconnect_interval: 0.5   # [s] between reconnection attempts after a drop

watchdog:
  check_interval: 0.01      # [s] how often the watchdog thread checks (sensor age, reads, forces, steps)
