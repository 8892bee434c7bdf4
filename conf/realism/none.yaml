# @package _global_
# The paper's task: no observation noise, no wind, thrust randomised by +-5% and drag by +-50%
# (conf/task/hover.yaml). `realism=robust` trains with the realism models on.
