B
backgroundJ ˜e;>˜e;>˜e;>˜e;>˜e;>˜e;>˜e;>˜e;>