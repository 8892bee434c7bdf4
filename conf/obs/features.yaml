# Visual features: 7 ground points in the current and 4 previous frames + last 3 actions, 82 values.
type: features
delay: 0.05          # command delay of the feature task, s
