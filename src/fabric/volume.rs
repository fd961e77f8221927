//! Fabric from labelled X-ray CT volumes (TIFF and HDF5): grains, contacts, normals, platens.
