"""Studies built on the core and engines: each one a ``qcar`` command's library.

  reproduce  the thesis' simulation study (§5.2, §5.3) with figures and a report
  compare    FxLMS against the industry batch method (TWR/RPC): error vs rig time
  scenarios  the rig scenarios ``compare`` plays: same / new recording, a drifting rig
  calibrate  the rig-like plant against the thesis' rig (Tables 3-5), robust selection
  fit        physical-parameter fitting (m_s, m_u, k_s, k_u, c_s) from recorded data
"""
