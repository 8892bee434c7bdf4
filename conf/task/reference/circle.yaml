# Horizontal circle flown at constant speed.
type: circle
center: [0.0, 0.0, 1.0]
radius: 1.0                # m
speed: 1.0                 # m/s
random_phase: true
