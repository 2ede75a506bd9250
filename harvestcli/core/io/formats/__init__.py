"""Label formats: COCO (canonical), YOLO, Pascal VOC, LabelMe, CVAT."""
