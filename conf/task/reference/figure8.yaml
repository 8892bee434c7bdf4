# Figure-8 (lemniscate of Gerono) in the horizontal plane at the center's height.
type: figure8
center: [0.0, 0.0, 1.0]
size: [2.0, 1.0]           # m: extent along x (2a), and b (the lobes reach y = +-b/2)
speed: 1.0                 # m/s, peak speed (where the curve crosses the center)
random_phase: true         # each episode starts at a random point of the curve
