from harvestcli.core.names import FrameNames


def test_stems_are_unique_first_come_first_served():
    n = FrameNames()
    assert n.stem("x.png") == "x"
    assert n.stem("x.jpg") == "x_2"
    assert n.stem("sub/y.png") == "sub_y"
    assert n.stem("sub_y.png") == "sub_y_2"
    assert n.stem("X.PNG") == "X_3"  # case-insensitive file systems: X.png and x.png are one file
    assert n.stem("x.jpg") == "x_2"  # the same key, the same stem
    assert n.stem("/camera/color/image_raw@123") == "camera_color_image_raw_123"


def test_reserved_stems_of_an_earlier_run_are_kept():
    n = FrameNames()
    n.reserve("x.jpg", "x_2")
    n.reserve("x.png", "x")
    assert n.stem("x.png") == "x" and n.stem("x.jpg") == "x_2"
    assert n.stem("x.bmp") == "x_3"
