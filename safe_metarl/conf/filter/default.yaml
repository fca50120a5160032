# The ICCBF-QP safety filter.
qp: batched                # batched (torch dual active-set, exact; enumeration fallback) | enumerate (the active-set enumeration) | clarabel (the reference)
margin: none               # none: plain sampled condition (no inter-sample guarantee) | da: DA time-sampled margin
slack_weight: 100.0        # p in p * eps^2 of the CLF slack
param_source: "true"       # true: the episode's parameters (as the reference); nominal
