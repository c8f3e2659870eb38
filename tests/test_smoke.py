import numpy as np

import squealjax as sj


def test_default_vonwagner_has_a_critical_speed():
    r = sj.critical_result("vonwagner", "Omega", 1e-2, 1e4)
    assert r.status == sj.Status.CROSSING
    assert 1e-2 < float(r.value) < 1e4
    assert np.asarray(r.value).dtype == np.float64
