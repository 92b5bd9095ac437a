import numpy as np
import pytest

from ipicl.aperture import gaussian_expansion, profile

# numerics.md A.3: the expansions evaluated independently
A3 = {
    10: {0.0: 0.9873 - 0.0226j, 0.5: 0.9799 - 0.0235j, 0.9: 1.0629 + 0.0258j, 1.0: 0.4502 - 0.0003j,
         1.1: 0.0060 - 0.0316j, 1.5: -0.0035 + 0.0125j, 2.0: 0.0005 + 0.0007j},
    15: {0.0: 0.9987 - 0.0155j, 0.5: 0.9937 - 0.0181j, 0.9: 1.0321 + 0.1199j, 1.0: 0.4434 + 0.1041j,
         1.1: 0.0046 + 0.0103j, 1.5: 0.0008 - 0.0051j, 2.0: -0.0003 - 0.0000j},
}


@pytest.mark.parametrize("terms", [10, 15])
def test_reference_table(terms):
    for t, value in A3[terms].items():
        assert abs(profile(t, terms) - value) < 1.5e-4


@pytest.mark.parametrize("terms", [10, 15])
def test_expansion_reproduces_the_step(terms):
    A, B = gaussian_expansion(terms)
    assert A.shape == B.shape == (terms,)
    assert np.all(B.real > 0)
    inside = np.abs(profile(np.linspace(0, 0.85, 200), terms) - 1)
    outside = np.abs(profile(np.linspace(1.15, 3, 200), terms))
    assert inside.max() < (0.07 if terms == 10 else 0.125)
    assert outside.max() < (0.035 if terms == 10 else 0.014)
    assert abs(profile(1.0, terms)) == pytest.approx(0.45, abs=0.01)


def test_bad_terms():
    with pytest.raises(ValueError, match="terms"):
        gaussian_expansion(12)
