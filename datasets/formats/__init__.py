"""Built-in cloud format adapters, one module each. Importing this package registers them."""

from . import bag, depthimg, npy, pcd, ply, xyz  # noqa: F401
