# The ICCBF-QP safety filter.
qp: batched                # batched (torch dual active-set, exact; enumeration fallback) | enumerate (the active-set enumeration) | clarabel (the reference)
margin: da                 # da: DA time-sampled margin (safe between samples, the default) | none: plain sampled condition (no inter-sample guarantee)
slack_weight: 100.0        # p in p * eps^2 of the CLF slack
param_source: "true"       # true: the episode's parameters (as the reference); nominal
substeps: 1                # k: the filter re-solves every dt / k (margin for dt / k), the policy's gains held for dt
