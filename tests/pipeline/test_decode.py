import numpy as np
import pytest

from fzascan.pipeline import decode as D
from fzascan.pipeline.sim.qr import qr_modules


def _rendered(payload, module_px=4, invert=False):
    img = (1 - qr_modules(payload, version=2, ecc="M")).astype(np.float32)
    img = np.kron(img, np.ones((module_px, module_px), np.float32))
    return 1 - img if invert else img


@pytest.mark.parametrize("decoder", ["zbar", "wechat", "opencv", "zxing"])
def test_each_decoder_reads_a_clean_symbol(decoder):
    if decoder == "zxing" and not D.zxing_available():
        pytest.skip("zxing-cpp not installed")
    codes = D.decode(_rendered("PAY 42.00 EUR"), decoders=(decoder,))
    assert [c.text for c in codes] == ["PAY 42.00 EUR"]
    assert codes[0].decoder == decoder and len(codes[0].corners) >= 4


def test_order_and_stop_at_first():
    codes = D.decode(_rendered("first"), decoders=("opencv", "zbar"))
    assert [c.decoder for c in codes] == ["opencv"]
    both = D.decode(_rendered("first"), decoders=("opencv", "zbar"), stop_at_first=False)
    assert [c.text for c in both] == ["first"]  # deduplicated by text


def test_two_codes_in_one_image():
    img = np.hstack([_rendered("left"), _rendered("right")])
    texts = sorted(c.text for c in D.decode(img, decoders=("zbar",)))
    assert texts == ["left", "right"]


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((100, 100)),
        np.ones((100, 100)),
        np.full((5, 5), 0.5),
        np.full((100, 100), np.nan),
        np.zeros((0, 0)),
    ],
)
def test_blank_and_degenerate_images_decode_to_nothing(image):
    assert D.decode(image) == []


def test_values_outside_unit_range_are_stretched():
    codes = D.decode(_rendered("scaled") * 5000.0 - 1234.0)
    assert [c.text for c in codes] == ["scaled"]


def test_gray8_of_flat_and_nonfinite():
    assert np.all(D.to_gray8(np.full((4, 4), 3.0)) == 128)
    g = D.to_gray8(np.array([[0.0, np.inf], [1.0, np.nan]]))
    assert g.dtype == np.uint8


def test_decoder_configuration_is_checked():
    with pytest.raises(ValueError, match="unknown decoder"):
        D.check_decoders(["zbar", "magic"])
    with pytest.raises(ValueError, match="at least one"):
        D.check_decoders([])


def test_confirm_records_independent_agreement():
    img = _rendered("agree")
    codes = D.decode(img, decoders=("zbar", "wechat", "opencv"))
    assert [c.decoder for c in codes] == ["zbar"] and codes[0].confirmed_by == ()
    confirmed = D.confirm(img, codes, ("zbar", "wechat", "opencv"))
    assert confirmed[0].confirmed_by == ("opencv", "wechat")
    assert confirmed[0].to_dict()["confirmed_by"] == ["opencv", "wechat"]
    assert D.confirm(img, [], ("zbar",)) == []
