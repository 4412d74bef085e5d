"""Controllers: AL-iLQR tracking, MPPI, FlowMPPI and the safety controller."""
