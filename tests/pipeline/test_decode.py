import numpy as np
import pytest

from fzascan.pipeline import decode as D
from fzascan.pipeline.sim.qr import qr_modules
from tests.skips import missing


def _rendered(payload, module_px=4, invert=False):
    img = (1 - qr_modules(payload, version=2, ecc="M")).astype(np.float32)
    img = np.kron(img, np.ones((module_px, module_px), np.float32))
    return 1 - img if invert else img


@pytest.mark.parametrize("decoder", ["zbar", "wechat", "opencv", "zxing"])
def test_each_decoder_reads_a_clean_symbol(decoder):
    if decoder == "zxing" and not D.zxing_available():
        missing("test dependency 'zxing-cpp' is not installed")
    codes = D.decode(_rendered("PAY 42.00 EUR"), decoders=(decoder,))
    assert [c.text for c in codes] == ["PAY 42.00 EUR"]
    assert codes[0].decoder == decoder and len(codes[0].corners) >= 4


@pytest.mark.parametrize("decoder", ["zbar", "wechat", "opencv", "zxing"])
def test_each_decoder_reads_the_variants_it_is_spared_and_only_those_are_spared(decoder):
    """READS_ITSELF is a claim about each decoder: it reads those variants by itself, so the
    fallbacks never show them to it; the variants it cannot read it is still shown."""
    if decoder == "zxing" and not D.zxing_available():
        missing("test dependency 'zxing-cpp' is not installed")
    plain = _rendered("SPARED 7")
    views = {"invert": 1 - plain, "mirror": plain[:, ::-1].copy()}
    for variant, image in views.items():
        gray = D.to_gray8(image)
        own = [c.text for c in D.DECODERS[decoder](gray)]
        if variant in D.READS_ITSELF.get(decoder, frozenset()):
            assert own == ["SPARED 7"], f"{decoder} does not read a {variant}ed symbol by itself"
        else:  # shown the view, the decoder reads it through the fallback
            assert [c.text for c in D.decode(image, decoders=(decoder,))] == ["SPARED 7"]


def test_a_variant_every_decoder_reads_by_itself_is_not_tried(monkeypatch):
    shown: list[str] = []
    monkeypatch.setattr(D, "_variant", lambda gray, name: shown.append(name) or gray)
    assert D.decode(np.zeros((64, 64), np.uint8), decoders=("wechat",)) == []
    assert shown == ["invert"]  # WeChat reads mirrored symbols: the mirror view is not made
    shown.clear()
    assert D.decode(np.zeros((64, 64), np.uint8), decoders=("zbar", "wechat")) == []
    assert shown == ["invert", "mirror"]  # for zbar, which is shown both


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


def _tail_cases():
    rng = np.random.default_rng(20261217)
    n = 512 * 512
    yield rng.normal(size=(512, 512))  # a reconstruction's spread
    yield rng.integers(0, 4, n).astype(float)  # heavy ties across the thresholds
    yield np.sort(rng.exponential(size=n))[::-1]  # sorted, one long tail
    spikes = np.full(n, 2.0)
    spikes[rng.integers(0, n, 5)] = 9.0
    yield spikes  # nearly flat: thresholds that do not bracket (the whole-array path)
    yield rng.normal(size=20_000)  # just above the size where numpy's own is used
    yield rng.normal(size=999)  # below it


@pytest.mark.parametrize("case", list(range(6)))
@pytest.mark.parametrize("pcts", [(0.5, 99.5), (0.0, 100.0), (1.0, 99.0), (0.01, 99.99), (30.0, 70.0)])
def test_tail_percentiles_are_numpys_bit_for_bit(case, pcts):
    """to_gray8's percentiles come from the tails alone, and equal np.percentile's exactly: the
    decoders see the same image as before, so every scan gives the same bits."""
    values = np.asarray(list(_tail_cases())[case], dtype=np.float32)
    got = D.tail_percentiles(values, *pcts)
    want = np.percentile(values, list(pcts))
    assert got == (want[0], want[1]) and all(type(v) is np.float64 for v in got)


def test_to_gray8_stretches_between_the_percentiles_as_before():
    img = np.random.default_rng(3).normal(size=(300, 400)).astype(np.float32)
    lo, hi = np.percentile(img, [0.5, 99.5])
    expected = np.clip((img - lo) * np.float32(255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    assert np.array_equal(D.to_gray8(img), expected)
