"""Storage back ends. Only HDF5 for now (:mod:`squealjax.io.hdf5`)."""
