# Dense urban scenario: three drones whose routes cross at street intersections at the
# same altitude and (nearly) the same time, so the controller must deconflict them.
#
# Default world (services/common/scenario.py WorldSpec): 5 x 4 buildings, 15 x 15 x 40 m,
# 35 m centre to centre, centred on the origin. Streets (building-free corridors, 20 m
# wide) run along x = +-17.5, +-52.5 and y = 0, +-35; the city edge is x = +-87.5, y = +-70.
# Positions are world ENU metres (x east, y north, z up). Starts are on the ground.
# To adapt to another layout, move the street coordinates below; nothing else depends on them.
name: dense
description: >-
  Three drones on crossing street routes at 15 m: drone 0 flies west->east along y = 0,
  drone 1 north along x = +17.5 and drone 2 south along x = -17.5 then east along y = 0.
  Drone 0 meets drone 2 at (-17.5, 0) about 12.5 s after take-off and drone 1 at (17.5, 0)
  about 19.5 s after take-off.
seed: 7
world:
  rows: 4
  cols: 5
  spacing_m: 35.0
  randomize: false
wind_mps: 2.5
gusts: false
clock: realtime
duration_s: 90.0
controller: scripted
randomization:          # ranges used when world.randomize is true
  building_height_m: 10.0
  tree_position_m: 5.0
  tree_count: [5, 15]
  wind_mps: [1.0, 4.0]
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
  - # drone 0: street y = 0, west -> east
    start_enu_m: [-80.0, 0.0, 0.0]
    waypoints_enu_m:
      - [-80.0, 0.0, 15.0]
      - [80.0, 0.0, 15.0]
    speed_mps: 5.0
  - # drone 1: street x = +17.5, south -> north; reaches (17.5, 0) with drone 0
    start_enu_m: [17.5, -87.5, 0.0]
    waypoints_enu_m:
      - [17.5, -87.5, 15.0]
      - [17.5, 80.0, 15.0]
    speed_mps: 4.5
  - # drone 2: street x = -17.5 north -> south, then east along y = 0 behind drone 0
    start_enu_m: [-17.5, 62.5, 0.0]
    waypoints_enu_m:
      - [-17.5, 62.5, 15.0]
      - [-17.5, 0.0, 15.0]
      - [52.5, 0.0, 15.0]
    speed_mps: 5.0
