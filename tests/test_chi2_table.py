"""The gates' chi-square quantile table (``faults.chi2_isf``) is scipy's ``chdtri`` to the bit, and the
dk path's gates use it (no scipy.special import)."""

import numpy as np


def test_chi2_table_equals_scipy():
    from scipy.special import chdtri

    from cablepose.solvers.faults import _CHI2_ISF, chi2_isf

    for p, table in _CHI2_ISF.items():
        dof = np.arange(1, table.size + 1)
        np.testing.assert_array_equal(chi2_isf(dof, p), chdtri(dof, p))
        for d in (1, 2, table.size):
            assert chi2_isf(d, p) == chdtri(d, p)
        # outside the table: scipy's own
        assert chi2_isf(table.size + 3, p) == chdtri(table.size + 3, p)
    assert chi2_isf(np.array([2, 5]), 0.05).tolist() == chdtri(np.array([2, 5]), 0.05).tolist()
    assert chi2_isf(np.array([2.0, 5.0]), 1e-6).tolist() == chdtri(np.array([2.0, 5.0]), 1e-6).tolist()


def test_dk_path_does_not_import_scipy_special():
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "from cablepose.models.robot import load_robot\n"
            "from cablepose.solvers.dk import _statics_gate\n"
            "from cablepose.solvers.faults import gate_decide, GATE_CONSISTENCY_PROBABILITY\n"
            "r = load_robot()\n"
            "g = _statics_gate(r)\n"
            "gate_decide(np.array([[0, 1]]), np.array([[1.0, 1.1]]), np.array([9]), 1.0, None, np.array([3.0]))\n"
            "print(g, 'scipy.special' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1] == "False"
    from scipy.special import chdtri

    assert float(out[0]) == float(chdtri(2, 1e-3))
