"""Robot models: SE(3) in numpy and CasADi, joints and robots, relations and the set of robots that keep them."""
