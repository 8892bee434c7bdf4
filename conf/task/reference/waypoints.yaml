# Random waypoint sequences: `count` points drawn per episode uniformly in [low, high], joined by
# straight segments flown at constant speed from the first; the reference stops at the last.
type: waypoints
count: 6
low: [-1.5, -1.5, 0.7]
high: [1.5, 1.5, 1.8]
speed: 1.0                 # m/s
