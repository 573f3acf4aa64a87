# Sparse urban scenario: three drones on parallel streets at different altitudes; their
# routes never cross, so they rarely come within the separation distance.
#
# Default world (services/common/scenario.py WorldSpec): 5 x 4 buildings, 15 x 15 x 40 m,
# 35 m centre to centre, centred on the origin. Streets (building-free corridors, 20 m
# wide) run along x = +-17.5, +-52.5 and y = 0, +-35; the city edge is x = +-87.5, y = +-70.
# Positions are world ENU metres (x east, y north, z up). Starts are on the ground.
# To adapt to another layout, move the street coordinates below; nothing else depends on them.
name: sparse
description: >-
  Three drones on parallel east-west streets (y = +35, 0, -35) at 12, 20 and 16 m; drone 1
  flies the opposite way. No two routes cross.
seed: 11
world:
  rows: 4
  cols: 5
  spacing_m: 35.0
  randomize: false
wind_mps: 2.0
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
  - # drone 0: street y = +35, west -> east at 12 m
    start_enu_m: [-80.0, 35.0, 0.0]
    waypoints_enu_m:
      - [-80.0, 35.0, 12.0]
      - [80.0, 35.0, 12.0]
    speed_mps: 5.0
  - # drone 1: street y = -35, east -> west at 16 m
    start_enu_m: [80.0, -35.0, 0.0]
    waypoints_enu_m:
      - [80.0, -35.0, 16.0]
      - [-80.0, -35.0, 16.0]
    speed_mps: 5.0
  - # drone 2: street y = 0, west -> east at 20 m
    start_enu_m: [-60.0, 0.0, 0.0]
    waypoints_enu_m:
      - [-60.0, 0.0, 20.0]
      - [60.0, 0.0, 20.0]
    speed_mps: 5.0
