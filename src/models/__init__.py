"""Networks: the IMPALA-CNN trunk (impala.py), the three critics (critics.py), the recurrent
actor-critic agent (agent.py), the navigation and SAVN agents, and `build_agent` (build.py)."""
