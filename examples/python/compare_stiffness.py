"""Cut the default sponge believed at three stiffnesses and compare the cuts.

    python examples/python/compare_stiffness.py

Each run takes about a minute. The controller measures the sag online, so the cut should
barely depend on the belief; the table printed says by how much it does.
"""

import viscut

rows = []
for factor in (0.5, 1.0, 2.0):
    # calibration.stiffness is the belief's relative error: 1.0 believes the sponge 2x stiff
    scen = viscut.make_scenario(set=[f"calibration.stiffness={factor - 1.0}", "calibration.density=0"])
    m = viscut.run(scen)
    rows.append((factor, m["cut"]["depth_error_mm"]["rms"], m["cut"]["path_deviation_mm"]["rms"], m["status"]))

print("believed stiffness / true   depth RMS (mm)   path RMS (mm)   status")
for factor, depth, path, status in rows:
    print(f"{factor:>26.1f}   {depth:>14.3f}   {path:>13.3f}   {status}")
