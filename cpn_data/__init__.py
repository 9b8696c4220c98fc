"""cpn_data: object sets, gripper geometry, antipodal labels, scenes, cameras, noise, TSDF and the HDF5 store."""
