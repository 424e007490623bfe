# Resolved configuration of the bench. Every physical parameter lives here, in SI units.
# Values are the paper's (Teixeira, Lépore, Ribeiro, COBEM 2003, Table 1) unless marked "chosen".
# Override any subset with --config FILE or --set dotted.key=value.

vehicle:                     # quarter car, Table 1
  ms: 300.0                  # body mass [kg]
  mr: 25.0                   # wheel mass [kg]
  ks: 18000.0                # suspension stiffness [N/m]
  kp: 160000.0               # tyre stiffness [N/m]
  cp: 40.0                   # tyre damping [Ns/m]

damper:                      # bellows damper; hydrodynamic sizing is chosen (Part A is not public)
  c_min: 450.0               # valve fully open [Ns/m], Table 1
  c_max: 2000.0              # valve at its smallest orifice [Ns/m], Table 1
  c0: 450.0                  # fixed laminar restrictor in series [Ns/m] (chosen)
  density: 870.0             # oil [kg/m^3] (chosen)
  viscosity: 0.03            # oil dynamic viscosity [Pa s] (chosen)
  bellows_diameter: 0.025    # effective bellows diameter [m] (chosen)
  seat_diameter: 0.060       # valve seat diameter [m]: flow periphery pi*D = 188 mm, sized so the
                             # fully open C is 453.4-468.2 Ns/m for |Vx| <= 0.45 m/s (chosen,
                             # docs/results.md "Valve sizing")
  land_length: 0.0002        # radial length of the valve land [m] (chosen)
  discharge_coefficient: 0.7 # orifice Cd (chosen)
  stem_diameter: 0.004       # unbalanced stem of the pressure-balanced core [m] (chosen)
  jet_angle: 1.2043          # orifice jet angle to the valve axis [rad] (69 deg, von Mises; chosen)
  gap_min: 2.5e-5            # smallest GAP the valve can set [m] (chosen)
  gap_max: 3.0e-4            # GAP fully open [m] (chosen)
  vx_max: 1.0                # |Vx| covered by the neural-fuzzy fit [m/s] (chosen)
  fuzzy_mfs: 6               # Gaussian membership functions per input of the direct model (chosen)

valve:                       # piezo valve core, eq. (5), Table 1
  mv: 0.2                    # core + actuator mass [kg]
  kv: 1.14e6                 # stiffness [N/m]
  cv: 47.7                   # viscous damping [Ns/m]
  force_limit: 1000.0        # PZT force limit [N] (chosen)
  dt: 6.57e-5                # valve / PID step [s], the paper's sampling time

pid:                         # valve position PID, eq. (6)
  gains: autotune            # autotune | paper | manual
  paper: {kp: 381.0, ki: 2.18e9, kd: 13130.0}
  manual: {kp: 3.2e6, ki: 5.4e9, kd: 1400.0}
  derivative_filter: 10.0    # N: derivative low pass Tf = 1/(N*wn), wn = sqrt(kv/mv) (chosen)
  settling_time: 0.002       # auto-tune target, 2 % settling [s]
  zeta: 0.707                # auto-tune target closed-loop damping

lqr:                         # STEP 1, designed with A(C = c_min)
  r: 1.0e-2
  q_set: text                # text | paper
  q_text: [1.0e3, 1.0e3, 1.0e6, 1.0e3]            # diag Q on [yS, yR, dyS, dyR]
  q_paper: [2.233e4, 2.291e4, 1.752e7, 7.187e5]   # diag Q on [yS-yR, dyR, yR, dyS-dyR]

supervisor:                  # STEPS 2-3
  rate_limit: 30400.0        # |dC/dt| limit [(Ns/m)/s]
  c_update: accumulate       # accumulate: C_opt = C_actual + dC (paper's text) | offset: C_opt = C_min + dC
  open_mode: instant         # instant (paper: "sets the valve totally open") | rate_limited
  rate_on: command           # command: |C_opt(k) - C_opt(k-1)| <= rate*period | actual: |C_opt - C_actual| <= rate*period
  gate: crossing             # crossing: |Vx| <= index or a sign change of Vx since the last tick opens the valve | sample: |Vx| <= index only
  estimator: full_state      # full_state | kalman (LQG)
  kalman:
    deflection_noise: 1.0e-5 # sensor noise std [m]
    acc_body_noise: 0.05     # [m/s^2]
    acc_wheel_noise: 0.5     # [m/s^2]
    road_velocity_psd: 1.0e-2 # process noise intensity of the road velocity [m^2/s]
    road_correlation_time: 0.5 # the estimator's road returns to its mean with this time [s] (chosen)
    seed: 1

strategies:                  # gains of the other semi-active laws (chosen; `hil compare`)
  skyhook: {c_sky: 2500.0}   # wanted force c_sky * dyS [Ns/m]
  groundhook: {c_ground: 1500.0}  # wanted force -c_ground * dyR [Ns/m]
  hybrid: {c_sky: 2500.0, c_ground: 1500.0, blend: 0.7}  # blend * skyhook + (1 - blend) * groundhook,
                             # each term gated by its own sign (hybrid) or not (hybrid_sum)

cases:                       # Table 2; mode: passive (C fixed, no valve) | active (the paper's law,
                             # gate at `index`) | soft | hard | skyhook_onoff | skyhook | groundhook
                             # | hybrid | hybrid_sum | lqr_clipped (hil.supervision.supervisor)
  passive: {mode: passive, c: 2000.0}
  active1: {mode: active, index: 1.0e-2}
  active2: {mode: active, index: 1.0e-4}

road:
  speed_kmh: 80.0            # paper
  profile: bumps             # bumps | iso8608 | csv
  # Hanning obstacles (chosen, see docs/results.md "Table 2"): two ("both obstacles"), 2.5 m long, 1.5 s
  # apart, reached 0.225 s and 1.725 s into a 3 s run. Length: system 1's valve is then active
  # 0.24 s per obstacle (paper: about 0.25 s). Spacing: the passive response to one obstacle has
  # decayed to 2.1 % of its peak (body mode decay rate 2.85 /s) before the next. Height: scaled so that
  # the passive body RMS is the paper's 1.23 mm (the passive car is linear in the road).
  bumps:
    - {position: 5.0, height: 0.00942, length: 2.5}
    - {position: 38.333, height: 0.00942, length: 2.5}
  iso8608: {road_class: C, length: 200.0, seed: 0}
  csv: {path: ""}            # two columns: distance [m], height [m]

simulation:
  dt: 6.57e-5                # integration step [s]
  duration: 3.0              # [s]

bench:
  tick: 1.0e-3               # plant tick [s]; the plant integrates over fixed sub-steps of simulation.dt
  controller_period: 1.0e-3  # supervisor period [s], a multiple of the tick; GAP_CMD is sent every tick
  quantize: true             # single-process bench: signals as the DBC carries them (false: exact)
  answer_ticks: 1            # pipeline: plant tick k uses the ECU answer to tick k - answer_ticks
  realtime_wait: 1.0e-3      # real time: longest wait past a tick's deadline for that answer [s]
  lockstep_timeout: 2.0      # lockstep: longest wait for that answer [s] (well above VM stalls)
  lockstep_expired_max: 3    # lockstep: expired waits after which the run ends, FAIL, naming the
                             # node that did not answer and the ticks (a finding, not a pace)
  startup_timeout: 60.0      # longest wait for every node's READY heartbeat [s]: a node's start is
                             # ~1 s of CPU on a 2-core VM, the first one on a machine compiles the
                             # kernels (~30 s); an emulated guest (TCG) needs minutes
  safe_after_cycles: 5       # ECU goes safe after this many periods without a valid command

verdict:                     # limits a bench run must meet to be valid (`hil run` exits 1 otherwise)
  late_ticks_max_pct: 5.0    # plant ticks later than half a tick [% of ticks]
  answer_timeouts_max_pct: 0.1  # ticks whose wait for the ECU's answer expired [% of ticks]: each
                             # ran with the older answer (counted, shown; the deviation below
                             # bounds its effect on the result)
  frames_lost_max: 0         # frames missing from E2E counter gaps, all receivers
  e2e_errors_max: 0          # frames with a bad CRC or length, all receivers
  error_frames_max: 0        # CAN error frames the runner received (a healthy bus has none)
  sim_deviation_max_pct: 5.0 # |RMS body bench / single-process simulation - 1| [%]
  safe_entries_max: 0        # ECU SAFE entries in a run without injected faults
  # Foreign traffic on the bus (docs/foreign-traffic.md; counted by the runner, which reads every
  # frame): up to this peak rate the datagrams that are no CAN frame and the frames of ids not in
  # the DBC (together) are survived and reported, and the run is judged as usual; above it the run
  # fails naming them. Chosen well below what every bench process absorbs (`hil bench foreign`).
  foreign_rate_max_per_s: 5000.0
  foreign_senders_max: 0     # frames of DBC ids failing their E2E check (not from their sender):
                             # they reach the nodes' receivers, which drop them (1 in 256 passes)

replay:                      # `hil replay`: the ECU's answers to a recorded run against the recorded ones
  gap_tolerance: 5.0e-7      # |GAP replayed - recorded| still equal [m] (0.2 % of the valve's range)
  f_valve_tolerance: 0.5     # |F_VALVE replayed - recorded| still equal [N]
  f_pzt_tolerance: 5.0       # |F_PZT replayed - recorded| still equal [N] (0.5 % of valve.force_limit)
  answer_lag_ticks: 0        # an answer this many PLANT_STATEs later than the recorded one's is still equal
  heartbeat_period_pct: 10.0 # a HEARTBEAT_ECU interval this far from the recorded median period [%] diverges

regression:                  # `hil test --baseline DIR`: each check's measured value against a baseline's
  tolerance_pct: 10.0        # a value that moved more than this [% of the larger of the two] is reported

bus:
  fd: true                   # CAN FD frames with bit-rate switch
  bitrate: 1000000           # nominal (arbitration) bit rate [bit/s]
  data_bitrate: 5000000      # data-phase bit rate [bit/s]
  max_load: 0.5              # `hil dbc check` fails above this worst-case load
