# The paper's own numbers (Singh & Zheng 2020, ../shared/paper/dynamic_value_estimation.tex), read by
# tools/paper_table.py. Nothing here is ours.
table1:
  source: "Table 1 (tab:procgen_comparison): final reward score, PPO and Dynamic PPO"
  setup: "500 training levels; PPO with 4 parallel workers of 50M steps each (200M in all); mean of 4 runs (§4.2)"
  scores:                 # game: {variant: score}; the paper reports no control-critic scores
    coinrun:   {baseline: 7.75,  dynamic: 9.16}
    caveflyer: {baseline: 6.82,  dynamic: 9.02}
    plunder:   {baseline: 5.88,  dynamic: 7.21}
    bigfish:   {baseline: 15.41, dynamic: 18.20}
    jumper:    {baseline: 6.61,  dynamic: 6.52}
    chaser:    {baseline: 7.41,  dynamic: 9.64}
    climber:   {baseline: 7.50,  dynamic: 8.14}
    dodgeball: {baseline: 9.85,  dynamic: 10.14}
    fruitbot:  {baseline: 4.21,  dynamic: 10.47}
    bossfight: {baseline: 10.33, dynamic: 10.75}
table2:
  source: "Table 2 (tab:visnav): SPL (%), success (%) and total reward on visual navigation"
  setup: "real AI2-THOR scenes, SAVN's models and 12 asynchronous A3C workers (§5.2); the split is not named"
  scores:                 # system: {metric: value}
    A3C:          {spl: 14.3,  success: 31.8, total_reward: 1.413}
    Dynamic A3C:  {spl: 15.4,  success: 36.5, total_reward: 1.638}
    SAVN:         {spl: 15.19, success: 37.1, total_reward: 1.652}
    Dynamic SAVN: {spl: 14.81, success: 38.7, total_reward: 1.824}
