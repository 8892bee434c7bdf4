# State observation: [p, vec(R), v, last 3 actions], 27 values.
type: state
delay: 0.03          # command delay of the state task, s
