# @package _global_
# The default scale: settings that train in minutes on a laptop CPU (conf/algo_obs/<algo>_<obs>.yaml).
