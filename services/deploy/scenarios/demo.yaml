# The `make demo` mission: three drones whose street routes cross, separated by altitude.
#
# Default world (services/common/scenario.py WorldSpec): 5 x 4 buildings, 15 x 15 x 40 m,
# 35 m centre to centre, centred on the origin. Streets (building-free corridors, 20 m
# wide) run along x = +-17.5, +-52.5 and y = 0, +-35; the city edge is x = +-87.5, y = +-70.
# Trees (8 m) stand in the parks. Positions are world ENU metres (x east, y north, z up);
# starts are on the ground. The policy climbs each drone straight up to its first waypoint's
# altitude, flies the waypoints in order along the streets, then lands at the last one.
#
# Crossings: drone 0 (12 m, east along y = 0) passes under drone 1 at (-17.5, 0) and under
# drone 2 at (17.5, 0); both fly at 20 m, so the vertical gap is 8 m > separation_m (5 m).
# Drones 1 and 2 stay 35 m apart on parallel streets. Each route is ~185 m (climb + streets +
# descent); at 5 m/s the whole demo takes ~70-90 s of sim time.
#
# To adapt to another layout, edit the street coordinates (STREET_* below) in the waypoints;
# nothing else depends on them. Keep flight altitudes in 12-20 m (over the trees, under the roofs).
#   STREET_X = -52.5, -17.5, 17.5, 52.5      STREET_Y = -35, 0, 35
name: demo
description: >-
  Three drones on crossing street routes under a 2.5 m/s east wind: drone 0 flies east along
  y = 0 at 12 m and turns north at x = 52.5; drone 1 flies north along x = -17.5 at 20 m and
  turns west at y = 35; drone 2 flies south along x = 17.5 at 20 m and turns east at y = -35.
  Drone 0 crosses both of the others' streets 8 m below them.
seed: 3
world:
  rows: 4
  cols: 5
  spacing_m: 35.0
  randomize: false
wind_mps: 2.5
gusts: false
clock: realtime
duration_s: 150.0
controller: scripted
safety:
  separation_m: 5.0
  lookahead_s: 10.0
  on_conflict: none
  on_loss_of_separation: none
  on_geofence: hold
  on_collision: estop
  estop_behaviour: hover
geofence_xy_m: 100.0
ceiling_m: 120.0
drones:
  - # drone 0: street y = 0 west -> east at 12 m, then north up street x = 52.5
    start_enu_m: [-75.0, 0.0, 0.0]
    waypoints_enu_m:
      - [-75.0, 0.0, 12.0]
      - [52.5, 0.0, 12.0]
      - [52.5, 35.0, 12.0]
    speed_mps: 5.0
    acceptance_radius_m: 2.0
  - # drone 1: street x = -17.5 south -> north at 20 m, then west along street y = 35
    start_enu_m: [-17.5, -75.0, 0.0]
    waypoints_enu_m:
      - [-17.5, -75.0, 20.0]
      - [-17.5, 35.0, 20.0]
      - [-52.5, 35.0, 20.0]
    speed_mps: 5.0
    acceptance_radius_m: 2.0
  - # drone 2: street x = 17.5 north -> south at 20 m, then east along street y = -35
    start_enu_m: [17.5, 75.0, 0.0]
    waypoints_enu_m:
      - [17.5, 75.0, 20.0]
      - [17.5, -35.0, 20.0]
      - [52.5, -35.0, 20.0]
    speed_mps: 5.0
    acceptance_radius_m: 2.0
